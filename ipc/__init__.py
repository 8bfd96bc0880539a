"""Shared-memory primitives between the processes of one host: no locks, no waiting, no pickle.

``seqlock`` publishes the newest value of a fixed-size record (one writer, any readers);
``ring`` passes every row of a fixed layout from one writer to one reader, in order. Both
check what they copy with a CRC, so they hold on weakly ordered CPUs too.
"""

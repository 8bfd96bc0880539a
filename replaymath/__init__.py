"""Replay maths and batch types: GAE, λ-decay, V-trace, importance resampling, the buffer."""

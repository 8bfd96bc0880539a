"""The actor: two processes on the robot's host, one folder each, and their contract.

- ``loop_side/``: the real-time process (``ppor actor`` runs it): the loop, its policy
  slots, pacing, telemetry, rollout writer, stats thread, and its handle on the bus;
- ``bus_side/``: the bus process it spawns: Zenoh, weights feeder, outbox, chunk assembly;
- ``shared_memory.py``: the memory they share, and who writes what, when;
- ``commands.py`` and ``options.py``: the command line, and the options both processes get.

``loop_side`` imports nothing of ``bus_side`` but its entry point (``bus_side.entry``), and
``bus_side`` nothing of ``loop_side`` (``pyproject.toml``'s import contracts).
"""

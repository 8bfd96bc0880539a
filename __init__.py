"""ppor: PPO with Replay, as an asynchronous actor-learner service for real robots.

``ppor.train``, ``ppor.evaluate`` and ``ppor.load_policy`` are the Python API (``ppor.api``),
imported on first use so that ``import ppor`` stays light.
"""

from typing import Any

__version__ = "0.1.0"
_API = ("train", "evaluate", "load_policy", "Policy")


def __getattr__(name: str) -> Any:
    if name in _API:
        from ppor import api

        return getattr(api, name)
    raise AttributeError(f"module 'ppor' has no attribute {name!r}")

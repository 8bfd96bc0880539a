"""SAC as a learner family: its family object (``family.py``, registered in
``learner.families``), losses (pure functions), presets, the gradient step, the serial trainer
and the learner process. It imports none of PPO's modules, only the learner's shared ones."""

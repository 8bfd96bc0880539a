"""SAC on ppor's learner: losses (pure functions), presets, the gradient step and the serial
trainer. The PPO variants live beside it in ``learner``; this folder is the one place for SAC."""

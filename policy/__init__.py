"""The policy every process shares: networks, observation normaliser, weights messages."""

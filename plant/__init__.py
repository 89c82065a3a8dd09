"""The world and the motor drivers: the plant process and the dynamics `formation sim` shares with it."""

LOCKSTEP_TIMEOUT = 1.0  # s the plant waits by default for a lockstep step's commands (plant, launcher, CLI)

"""The world and the motor drivers: the plant process and the dynamics `formation sim` shares with it."""

LOCKSTEP_PERCEPTION_TIMEOUT = 10.0  # s an agent of a lockstep run hears nothing before it safe-stops (the plant
# waits for the slowest live agent, as long as that takes: the others hear nothing meanwhile)
RESEND = 1.0  # s a lockstep step waits for an agent before its perception is sent again (plant, CLI help)

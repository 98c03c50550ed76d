"""Running the system: the in-process reference run, the fleet launcher, its zygote, service processes and router."""

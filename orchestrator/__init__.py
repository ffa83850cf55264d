"""The loop that runs the services together: policy rollouts in the simulator instructed by the
oracle or by the MPM (later the MCM's corrections). It may use every service; services never
use it or each other."""

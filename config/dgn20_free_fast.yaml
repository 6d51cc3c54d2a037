# dgn20 free-running as fast as the protocol allows on one host: all 20 routers in one
# process with their own policy node called directly (policy_colocated), ticks chained
# (1 ms timers). The benchmark's fastest configuration (README, "Measured").
# `dgn-routing launch config/dgn20_free_fast.yaml --duration 30`
dgn_routing:
  ros__parameters:
    topology: dgn20
    packets: 40
    seed: 0
    mode: free-running
    tick_period_ms: 1.0
    ticks: 0
    policy: "dgn:dgn20"
    policy_deadline_ms: 500.0
    policy_colocated: true
    routers_per_process: 20
    status_every: 1000
    respawn: true  # the launcher restarts a router, policy, trainer or recorder process that dies

# dgn20 free-running: every router on its own 20 ms timer (neighbours stay in step through
# their messages), the traffic source replaces each ended packet at once.
# `dgn-routing launch config/dgn20_free.yaml --duration 30`
dgn_routing:
  ros__parameters:
    topology: dgn20
    packets: 40
    seed: 0
    mode: free-running
    tick_period_ms: 20.0
    ticks: 0
    policy: "dgn:dgn20"
    policy_deadline_ms: 200.0
    routers_per_process: 5
    status_every: 100
    respawn: true  # the launcher restarts a router, policy, trainer or recorder process that dies

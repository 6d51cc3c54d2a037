# dgn20 as ROS processes, lockstep (deterministic: the same seed gives the same deliveries
# as the in-process simulator). `dgn-routing launch config/dgn20_lockstep.yaml`
dgn_routing:
  ros__parameters:
    topology: dgn20
    packets: 40
    arrival: "true"
    ttl: 0
    neighbours: 3
    seed: 0
    mode: lockstep
    ticks: 1000
    policy: "dgn:dgn20"
    policy_deadline_ms: 2000.0
    policy_nodes: 1
    trainer: false
    record: ""
    routers_per_process: 5
    respawn: true  # the launcher restarts a router, policy, trainer or recorder process that dies
    status_every: 100

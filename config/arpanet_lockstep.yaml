# A real operator network (Topology Zoo Arpanet19728, 29 routers, shipped; CC BY 4.0) with
# the generalising policy. `dgn-routing launch config/arpanet_lockstep.yaml`
dgn_routing:
  ros__parameters:
    topology: "zoo:Arpanet19728"
    largest_component: true
    packets: 40
    seed: 0
    mode: lockstep
    ticks: 500
    policy: "dgn:general"
    routers_per_process: 10
    status_every: 100
    respawn: true  # the launcher restarts a router, policy, trainer or recorder process that dies

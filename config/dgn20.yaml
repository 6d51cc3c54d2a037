# The original scenario on dgn20, with the true-arrival rule (set arrival: dispatch for the
# original's credit-at-dispatch). `dgn-routing simulate --config config/dgn20.yaml`.
dgn_routing:
  ros__parameters:
    topology: dgn20
    packets: 20
    arrival: "true"
    ttl: 0
    neighbours: 3
    steps: 20000
    warmup: 1000
    batch: 8
    seed: 0
    policy: shortest-bl

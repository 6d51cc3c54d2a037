# One packet's observation (spec version in the exchange header) and its neighbourhood.
uint16 slot
float32[] features
int32[] neighbours  # slots of the first K other packets at the same or an adjacent router, -1 = none

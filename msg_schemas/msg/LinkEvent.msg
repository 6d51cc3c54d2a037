# A release (arrival) or a claim on a link, sent to the link's arbiter.
int32 link
uint16 slot
float64 size
bool is_claim

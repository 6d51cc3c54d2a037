# The arbiter's answer to a claim.
int32 link
uint16 slot
bool ok

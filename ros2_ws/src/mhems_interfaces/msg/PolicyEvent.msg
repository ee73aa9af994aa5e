# A policy / strategy load request and its outcome, published by the EMS controller.
std_msgs/Header header
uint32 step                   # first step the policy applies to (accepted) or the step at refusal
string path                   # policy file requested
string policy_sha256          # sha256 of the file (empty if unreadable)
bool accepted                 # true if the policy is now in use
string reason                 # why it was refused, or "ok"
string strategy               # EMS strategy of the file (mhems.strategies registry name)

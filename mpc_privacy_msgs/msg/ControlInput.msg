# The input the proxy sends to the plant (trusted link proxy → plant).
uint8 SOURCE_MPC = 0          # first block of the recovered MPC solution
uint8 SOURCE_FALLBACK = 1     # the proxy's fallback (shifted previous plan) after a missing/invalid answer
uint8 SOURCE_HOLD = 2         # the plant's own safe hold input (no valid input by the deadline)

std_msgs/Header header
uint64 step                   # the plant step k this input is for
float64[] u                   # u_k (m); quadruple tank: pump voltages in V, within [u_min, u_max]
uint8 source                  # one of SOURCE_*

# What the plant publishes each step (trusted link plant → proxy).
std_msgs/Header header
uint64 step                   # plant step k
float64[] x                   # state x_k (n); for the quadruple tank: tank-level deviations in cm
float64[] y                   # output y_k = C x_k (p); quadruple tank: sensor voltages in V

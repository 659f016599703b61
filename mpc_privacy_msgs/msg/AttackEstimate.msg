# What the eavesdropper (the curious cloud) has inferred so far.
std_msgs/Header header
string attack                 # name of the attack (e.g. "theorem6", "exact_spectrum", "theorem3")
string mechanism              # the mechanism observed
uint64 instances_used         # number of instances the estimate rests on
uint64 last_instance          # index of the newest instance used
Matrix a_hat                  # Â (up to similarity unless the attack claims A itself); empty if not estimated
Matrix b_hat                  # B̂ (same basis as Â); empty if not estimated
float64[] eig_real            # eigenvalues of Â, real parts
float64[] eig_imag            # eigenvalues of Â, imaginary parts
string[] residual_names       # names of the diagnostics below (e.g. "E0_theta_minus_I")
float64[] residuals           # their values
# Evaluation against ground truth, only when the eavesdropper was given a ground-truth model file
# (NaN otherwise): max relative eigenvalue error after optimal matching, ‖Â − A‖_F/‖A‖_F, ‖B̂ − B‖_F/‖B‖_F.
bool has_ground_truth
float64 eig_rel_error
float64 eps_a
float64 eps_b

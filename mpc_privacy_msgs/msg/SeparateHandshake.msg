# The separate-form handshake (Section 3): the transformed model eq:lin_transformed, the transformed
# cost eq:mod_cost and the transformed bounds. Sent once per key epoch, reliable + transient_local.
# The cloud solves its own MPC in transformed coordinates from this alone.
std_msgs/Header header
uint32 key_epoch
string mechanism              # separate | separate_affine | separate_lifted | ...
uint32 horizon                # prediction horizon N
Matrix a                      # Ã (ñ × ñ)
Matrix b                      # B̃ (ñ × m̃)
Matrix c                      # C̃ (p̃ × ñ)
Matrix m                      # M̃ ((ñ + m̃) × (ñ + m̃)), stage cost of [x̃; ũ]
Matrix p                      # P̃ (ñ × ñ), terminal cost
Matrix ex                     # input-type constraints lo_u ≤ Ex x̃_k + Eu ũ_k ≤ hi_u (q_u × ñ)
Matrix eu                     # (q_u × m̃)
float64[] u_lo                # (q_u), −inf allowed
float64[] u_hi                # (q_u), +inf allowed
Matrix cy                     # output constraints lo_y ≤ Cy x̃_k ≤ hi_y (q_y × ñ)
float64[] y_lo                # (q_y)
float64[] y_hi                # (q_y)
float64[] state_offset        # affine offsets of eq:affine_tr where the mechanism uses them (else empty)
float64[] input_offset
float64[] output_offset

# What is proven about one estimate: whether it is the global minimum of the weak-perspective
# reprojection problem (eq. (11) of Yang & Carlone, "In Perfect Shape", 2020).
#
# certified is true only when lower_bound, which is valid whatever the numerical solver
# returned, lies within gap_tolerance of objective, relative as in eq. (24). Solvers that
# prove nothing (e.g. altern), and rejected detections, report certified false,
# lower_bound -inf and relative_gap +inf. No value is NaN.

# The estimate is provably globally optimal (relative_gap <= gap_tolerance).
bool certified

# The value of eq. (11) at the estimate: weighted squared reprojection error, pixels^2
# (times the keypoint weights). 0 for a rejected detection.
float64 objective

# A valid lower bound on the minimum of eq. (11), same units as objective; -inf when there
# is none.
float64 lower_bound

# (objective - lower_bound) / max(objective, 1e-6 * f0), f0 = the objective of the zero
# shape (eq. (24)); +inf when there is no bound.
float64 relative_gap

# The relative gap up to which an estimate counts as certified (0 when rejected).
float64 gap_tolerance

# Where the bound came from and why the estimate is (not) certified, one line of text.
string reason

# The 3D pose and shape of one detected object, estimated from its 2D keypoints, with what
# is proven about them.
#
# A rejected detection keeps its entry: level ERROR, message says why, the identity pose,
# no coefficients and keypoints, scale 0, an empty inlier mask. No field is ever NaN, and
# every pose, coefficient and keypoint is finite; the only non-finite values are
# certificate.lower_bound (-inf) and certificate.relative_gap (+inf) when there is no bound
# (see ShapeCertificate), and reprojection_rms (+inf) when a keypoint of the pose lies
# behind the camera.

# Levels of `level`, the same values as diagnostic_msgs/DiagnosticStatus.
# OK: an estimate to trust (shape_sharp: a decisive, unambiguous consensus; other solvers:
# certified globally optimal). Whether it is certified is in `certificate`.
uint8 OK=0
# WARN: estimated, but suspect (e.g. not certified: a local solver, or a gap above the
# tolerance); message says why.
uint8 WARN=1
# ERROR: the detection was rejected (bad input) or the solver failed; no estimate.
uint8 ERROR=2

# Values of `units`.
string UNITS_METRES="m"
string UNITS_PIXELS="px"

# Values of `coefficient_convention`.
string COEFFICIENTS_NORMALIZED="normalized"
string COEFFICIENTS_WEAK_PERSPECTIVE="weak_perspective"

# ---------------------------------------------------------------- which detection
# Position of the detection in the input message (PointCloud2 input: its detection id).
uint32 index

# The object track this detection belongs to; empty when there is none (tracking off, or the
# detection is not associated to a track yet).
string track_id

# Object category, one of the node's `categories` (e.g. "car").
string category

# The solver that produced the estimate (e.g. "shape_sharp", "shape_star").
string solver

# ---------------------------------------------------------------- status
# OK, WARN or ERROR (above).
uint8 level

# Why: the certificate's reason, or the error naming the problem
# (e.g. "keypoints: 10000 keypoints, but the model of 'car' has 26").
string message

# ---------------------------------------------------------------- pose
# From the model frame to the frame of the header (the camera optical frame, REP-103:
# x right, y down, z forward). orientation: the rotation R. position: the model origin.
# With metric true, position is in `units` (metres for models in m, cm or mm; the model's
# own units for a unitless model). With metric false (no intrinsics), position is
# (t_u, t_v, 0): the pixel position of the image of the model origin under weak
# perspective (eq. (15)), and units is "px".
geometry_msgs/Pose pose

# Whether the position is a metric position in the camera frame (the node had intrinsics).
bool metric

# Units of pose.position and of keypoints: "m", "px", or the model's units ("" when
# rejected).
string units

# With intrinsics: whether the full-perspective refinement (solvePnP) of the
# weak-perspective pose was kept, and the reprojection RMS error of the final pose over the
# keypoints used, pixels (+inf when one of them lies behind the camera). false and 0
# without intrinsics.
bool perspective_refined
float64 reprojection_rms

# ---------------------------------------------------------------- shape
# Convention of `coefficients`:
#  "normalized": c / scale, the weights of the model's basis shapes (exemplars) in the
#   estimated shape, summing to 1; the shape is sum_k coefficients[k] * B_k in model units;
#  "weak_perspective": the solver's c of eq. (11) as estimated (scale included, pixels per
#   model unit).
string coefficient_convention

# One coefficient per basis shape of the category's model, in the model's order (empty when
# rejected).
float64[] coefficients

# The weak-perspective scale s = sum_k c_k: pixels (image u axis) per model unit. With
# intrinsics the depth is about f_x / s model units. 0 when rejected.
float64 scale

# The reconstructed model keypoints in the header's frame, in the units of `units`, one per
# model keypoint in model order (what ~/markers draws).
geometry_msgs/Point[] keypoints

# ---------------------------------------------------------------- keypoints used
# One entry per model keypoint, in model order: true when the robust solver kept it as an
# inlier. Empty when the solver does not classify keypoints (non-robust solvers use every
# visible keypoint) and when rejected.
bool[] inliers

# Keypoints with weight > 0 (observed, with a score above the node's threshold).
uint32 visible_keypoints

# Keypoints the final estimate rests on: visible and inliers.
uint32 inlier_keypoints

# Iterations of the robust solver (graduated non-convexity); 0 for the others.
uint32 iterations

# ---------------------------------------------------------------- proof and cost
ShapeCertificate certificate

# The shape of the track fused over its frames (the convention of coefficients; empty without
# a track or before its first fusion): the object's coefficients are constant, so this is the
# estimate to use for the shape, coefficients that of this frame alone. (It stands before a
# float64 on purpose: an empty float64[] followed by a field that is not 8-byte aligned is
# padded differently by Fast-CDR and by rosbags, the bag tools' reader.)
float64[] fused_coefficients

# This frame's pose re-fitted with the shape held at fused_coefficients, on this frame's
# inliers (as pose: model -> the header's frame, in `units`): the pose to use on a track. The
# fused shape fixes the object's size, and with it the depth, better than one frame does (on
# the car streams the median position error is 0.2-0.8 times the frame's own). Valid only when
# fused_pose_valid (a track with a fused shape, and intrinsics); else the identity pose.
geometry_msgs/Pose fused_pose
bool fused_pose_valid

# Wall time spent estimating this detection, seconds.
float64 solve_time

# ---------------------------------------------------------------- the track's certificate
# The stamp of the newest frame of this detection's track whose estimate was certified (this
# message's own, or one on ~/certified), as the node knew it when publishing this message;
# zero when the track has no certified frame yet, or there is no track. header.stamp minus it
# is the age of the track's certificate.
builtin_interfaces/Time track_certified_stamp

# The estimates of one input frame (one keypoint message), published once per frame.
#
# Every detection of the input has one entry, in input order, rejected ones included
# (level ERROR), so estimates[i] describes the same detection as pose i of the node's
# geometry_msgs/PoseArray and marker id estimates[i].index of its MarkerArray.

# The input's header: its stamp, and the frame of the poses (the camera optical frame).
# An input without a header (std_msgs/Float32MultiArray) is stamped with the node's clock
# at reception, and has the frame id of the node's other outputs.
std_msgs/Header header

# One per detection, in input order.
ShapeEstimate[] estimates

# Wall time the node spent on the whole frame (every detection), seconds.
float64 process_time

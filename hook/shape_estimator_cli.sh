# Puts the command-line tools (shape-eval, shape-bag, ..., in lib/shape_estimator for ros2 run)
# on PATH when a colcon workspace is sourced; registered by colcon.pkg, installed by setup.py.
_colcon_prepend_unique_value PATH "$COLCON_CURRENT_PREFIX/lib/shape_estimator"

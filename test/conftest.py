"""pytest configuration shared by the test files (kept minimal)."""


def pytest_configure(config):
    # Tests that start DDS participants (loopback only, see test/ros_testing.py).
    # Run them alone with `-m ros`, or skip them with `-m "not ros"`.
    config.addinivalue_line('markers', 'ros: uses real DDS on loopback and starts ROS node processes')

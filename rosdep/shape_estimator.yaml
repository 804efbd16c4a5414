# rosdep keys for the pip packages that rosdep's database (ros/rosdistro rosdep/python.yaml)
# does not have. Register this file once, then rosdep resolves package.xml:
#   echo "yaml file://$PWD/rosdep/shape_estimator.yaml" | \
#       sudo tee /etc/ros/rosdep/sources.list.d/50-shape-estimator.list
#   rosdep update && rosdep install --from-paths . --ignore-src -y
python3-scs-pip:
  debian:
    pip:
      packages: [scs]
  fedora:
    pip:
      packages: [scs]
  ubuntu:
    pip:
      packages: [scs]
python3-highspy-pip:
  debian:
    pip:
      packages: [highspy]
  fedora:
    pip:
      packages: [highspy]
  ubuntu:
    pip:
      packages: [highspy]
python3-clarabel-pip:
  debian:
    pip:
      packages: [clarabel]
  fedora:
    pip:
      packages: [clarabel]
  ubuntu:
    pip:
      packages: [clarabel]
python3-rosbags-pip:
  debian:
    pip:
      packages: [rosbags]
  fedora:
    pip:
      packages: [rosbags]
  ubuntu:
    pip:
      packages: [rosbags]

# The beacons detected at header.stamp (the robot's clock). An empty list says none
# was detected, which is information too: publish it.

std_msgs/Header header

BeaconDetection[] detections

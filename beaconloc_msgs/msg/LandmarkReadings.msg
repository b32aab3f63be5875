# The landmark readings of one sensor sweep, all taken at header.stamp (the robot's
# clock); header.frame_id is the robot frame they are in (e.g. base_link).

std_msgs/Header header

# The readings; an empty list says the sweep saw no landmark.
LandmarkReading[] readings

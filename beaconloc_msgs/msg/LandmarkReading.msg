# One range-bearing reading of a map landmark, in the robot frame (REP-103: x forward,
# y left, angles counter-clockwise).

# The map landmark's id; -1 when the robot cannot tell which landmark it saw.
int64 id

# Distance from the robot's centre to the landmark (m, >= 0).
float64 range

# Direction of the landmark from the robot's heading (rad, counter-clockwise positive).
float64 bearing

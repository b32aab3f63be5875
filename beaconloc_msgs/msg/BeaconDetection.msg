# One artificial beacon (IR or radio) the robot detected.

# The beacon's id as registered in the map (at most 64 characters).
string id

# Received signal strength (dBm); NaN when the beacon reports none.
float64 rssi

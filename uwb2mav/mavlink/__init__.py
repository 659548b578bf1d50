"""MAVLink out: links, the relative-frame to NED conversion, pose and ground-station messages."""

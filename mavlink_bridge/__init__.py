"""MAVLink layer and camera-stream wire format shared by visavoid and sim."""

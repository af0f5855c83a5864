"""What the Kinect sees: self- and furniture occlusion, the Kinect v1 / OpenNI skeleton model."""

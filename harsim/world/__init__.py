"""The person and the room: body shapes and their MuJoCo model, batch forward kinematics, the camera's place."""

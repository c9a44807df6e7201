"""What runs in the loop's process on the rig PC: the loop and its compiled decision, the
link to the driver, the supervisor, telemetry, the daemon and its control socket.

It imports the controller and the configuration, never the simulator or the tuner."""

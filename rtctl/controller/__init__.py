"""What a controller is: the chapter-3 law (symbolic), its gains files, the LQR peer, the
estimator's design and compiled estimate, and the compiled kernel that runs them.

Nothing here imports the runtime, the simulator or the tuner."""

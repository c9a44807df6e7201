"""What ``rtctl tune`` offers on its command line, kept apart from the tuner so that building
the CLI's parser (also the daemon's, at start-up) imports nothing heavy."""

DEFAULT_BUDGET = 320   # candidates per search (population x generations), law and LQR peer alike
OBJECTIVES = ("region", "book", "axis", "swing")

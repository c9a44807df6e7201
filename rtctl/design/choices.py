"""What ``rtctl tune`` offers on its command line, kept apart from the tuner so that building
the CLI's parser (also the daemon's, at start-up) imports nothing heavy."""

DEFAULT_BUDGET = 320   # candidates per search (population x generations), law and LQR peer alike
POLISH_BUDGET = 64     # candidates a polish evaluates per design
REST_BUDGET = 160      # and a rest stage's search (few of its candidates pass all its bounds)
MIN_POLISH_BUDGET = 12  # a population of 6 and one generation
OBJECTIVES = ("region", "book", "axis", "swing")

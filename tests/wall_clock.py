"""Loop settings for the default set's tests that run a real daemon loop on the wall clock
to judge its logic (modes, trips for a lost disk, socket or link): on a loaded machine the
loop misses its rate now and then, and a timing trip there would be the machine's, not the
logic's. The timing trips themselves are tested in the supervisor's unit tests and on the
wall clock in the ``realtime`` set."""

LOGIC_NOT_TIMING = {"max_missed_sensors": 1000, "overrun_bucket_capacity": 1e6}

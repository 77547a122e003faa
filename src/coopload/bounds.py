"""The numeric bounds every request, session and robot description is held to (SI units).

Standard library only: the robot sanitiser (coopload/robots/description.py) and the pydantic
schemas (coopload/service/schemas/) both check numbers against them.
"""

#: Most arms in one request: cooperative manipulation uses 2 to 4 arms; 8 leaves room for a
#: multi-robot cell while keeping a request's work (and the schema's size) bounded.
MAX_ARMS = 8
#: Most joints per arm: a 7-DOF arm plus a few extra axes (a linear rail, a torso, a tool
#: joint). Small, so the schema can spell out "every row of the Jacobian has n entries".
MAX_JOINTS = 12
#: Largest magnitude accepted for any number (SI units). Far past any physical
#: cooperative-manipulation value, and small enough that every product the
#: allocator forms stays finite, so a request can never overflow to inf/NaN.
MAX_ABS = 1e6
#: Largest |coordinate| of a position [m] (grasp vectors, object and base positions, tool offsets):
#: a work cell, not a planet. With share weights in [MIN_SHARE, MAX_SHARE] this bounds the
#: condition number of G W G^T, so every request the schema accepts has a well-defined G^W.
MAX_POSITION = 10.0
MIN_SHARE, MAX_SHARE = 1e-3, 1e3
#: Limits (torque and internal bounds) lie in [MIN_LIMIT, MAX_LIMIT].
MIN_LIMIT, MAX_LIMIT = 1e-6, 1e9
#: Time limits a request may ask for [ms]: from 1 us (below any solve: a request that must time
#: out) to MAX_TIME_LIMIT_MS.
MIN_TIME_LIMIT_MS = 1e-3
#: Longest time limit a request may ask for [ms]. An allocation takes microseconds to a few
#: milliseconds; 1 s is far above that and well under the worker watchdog (10 s), so no
#: request can hold a worker long enough to stall the service.
MAX_TIME_LIMIT_MS = 1000.0
#: Largest tick number of a session (exact in a double, so JSON keeps it).
MAX_SEQ = 2**53
#: Largest |t| of a session tick [s] (about 30 years).
MAX_TICK_TIME = 1e9

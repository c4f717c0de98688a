"""Event times for records that go through a live service or a monitor given real receive times.

The pipeline rejects samples stamped more than ``max_future_s`` (5 s) after they were received
(a sensor clock gone wrong), so such records start in the past: on the whole hour two hours
before the test session began (whole seconds keep the update boundaries where a fixed start
puts them)."""

from __future__ import annotations

import time

HOUR_NS = 3600 * 10**9
RECENT_T0 = (time.time_ns() // HOUR_NS - 2) * HOUR_NS

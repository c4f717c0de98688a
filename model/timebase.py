"""Time in moorwatch: integer nanoseconds since the Unix epoch (UTC). Event time is the sensor's
own sample time; receive and log times are the wall clock of the process that got them."""

#: nanoseconds per second
NS = 1_000_000_000

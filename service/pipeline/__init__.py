"""The shared pipeline: wind messages in, estimates, loads, probabilities and alerts out, through
the sinks. Used alike by the live service (``moorwatch.service.live``, Zenoh) and by replay
(``moorwatch.replay``, MCAP); it imports neither zenoh nor rerun.

``protocol``: the wire messages; ``config``: the service configuration; ``modelfile``: model
files; ``site``: one site's pipeline and the loads step; ``sites``: the pipelines of a
configuration; ``monitor``: counting, rejection and the sinks around the site pipelines;
``sinks``: the sink protocol, MCAP and memory sinks.
"""

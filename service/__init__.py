"""moorwatch's application layer above the numerical core (``moorwatch.model``).

``pipeline``: the shared pipeline (messages, configuration, model files, site pipelines, the
monitor, sinks), free of zenoh and rerun; ``live``: the live service over Zenoh; ``simulate``: a
simulated sensor over Zenoh; ``rerun_sink``: the Rerun view; ``cli``: the command line, above
the live service and replay (``moorwatch.replay``). See docs/architecture.md.
"""

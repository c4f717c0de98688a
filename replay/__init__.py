"""Replay of recorded MCAP logs through the live pipeline.

``reader`` scans logs linearly (constant memory; logs whose writer died, up to their last
complete chunk); ``sources`` turns a moorwatch log, or another recorder's JSON log through a
field mapping, back into the inputs the service received; ``run`` feeds them through
:class:`moorwatch.service.pipeline.monitor.Monitor` (the live service's core) into the same sinks and compares
with the recorded outputs; ``report`` summarises a log in numbers, plots and a page;
``commands`` holds `moorwatch replay | compare | report`.
"""

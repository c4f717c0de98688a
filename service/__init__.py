"""moorwatch's application shell: command line, model files, reports and the live service.

It gathers inputs (files, and Zenoh in the live service), calls the pure core in ``model`` and
writes outputs (terminal, JSON, plots, MCAP, Rerun).
"""

"""The command line (``moorwatch``) and its commands, above both sources (the live service and
replay): ``main`` parses and dispatches; ``analyze``, ``calibrate``, ``commands`` (serve, router,
simulate, demo, recover) and ``replay`` (replay, compare, report) carry them out."""

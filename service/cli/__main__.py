from moorwatch.service.cli.main import entry

entry()

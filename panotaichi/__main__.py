from panotaichi.cli import entry

raise SystemExit(entry())

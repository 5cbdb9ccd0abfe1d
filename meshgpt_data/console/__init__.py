"""What both command-line tools share, below every other layer: the Typer app and its help
(:mod:`.app`), Ctrl-C and SIGTERM handling (:mod:`.signals`) and progress on stderr
(:mod:`.progress`)."""

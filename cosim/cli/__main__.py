"""`python -m cosim.cli`: the quadmpc command."""

from cosim.cli.main import command

command()

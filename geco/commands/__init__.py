"""The ``geco`` command's subcommands (``geco.cli`` lists them): their flags and runs."""

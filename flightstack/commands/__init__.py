"""One module per command of the flightstack CLI."""

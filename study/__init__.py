"""The embedded study: the paper's whole experiment (Table I/II) on simulator scenes, as one command."""

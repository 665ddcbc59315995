"""`sopra bench`: speed figures measured on this machine, each beside a baseline of the same run."""

"""The policy room: policies that map an ABF position to a swimming direction, their training and evaluation."""

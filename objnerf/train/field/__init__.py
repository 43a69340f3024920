"""The object's field: the hash encoding, the small MLPs, and what this CPU can run them with."""

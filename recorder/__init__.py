"""The continuous recorder: every message of a loop to rotating MCAP files."""

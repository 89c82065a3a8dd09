"""Log tools: reading, checking, comparing, replaying and exporting recordings, and the metrics and
figures computed from them."""

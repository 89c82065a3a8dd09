"""Foxglove views: the live view of a running fleet, the playback server of a recording and the layout."""

"""base_station package."""

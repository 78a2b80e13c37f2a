"""jparking."""

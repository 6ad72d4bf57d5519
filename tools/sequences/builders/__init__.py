"""One module per constructed sequence; each documents how it is made (the registry is ../registry.py)."""

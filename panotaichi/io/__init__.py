"""Input and output of scenes and labels (see FORMATS.md)."""

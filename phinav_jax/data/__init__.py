"""Episodes and their language: path facts, the stand-in human annotator, and the vocabulary."""

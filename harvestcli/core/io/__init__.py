"""Reading and writing frames, recordings and label formats."""

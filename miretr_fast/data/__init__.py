"""Synthetic multi-instance scenes (complete and bin-picking protocols), datasets, collate and ground truth."""

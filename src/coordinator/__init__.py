"""The central side: cost matrix assembly, association tree algorithms, broadcast."""

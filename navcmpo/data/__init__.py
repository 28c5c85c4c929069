"""Datasets: build (simulator), ingest (external), labels and the training loader."""

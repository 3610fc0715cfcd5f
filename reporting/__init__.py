"""report.py's pieces: finished runs and references, statistics, tables and figures; report.py writes the pages."""

"""What a run leaves for people: report.md, plots, MCAP export and the paper's tables."""

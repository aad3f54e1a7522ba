"""Analysis: hypervolume, attainment, statistics and reports over run files."""

"""The studies: bench, rekey study, figures and plots, offline analysis."""

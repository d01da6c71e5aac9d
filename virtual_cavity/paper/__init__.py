"""The reproduction of the paper (vcav paper): runs, estimators, verdicts, report."""

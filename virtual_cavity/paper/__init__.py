"""The reproduction of the paper (vcav paper): specs, runs, estimators, predictions, results,
verdicts, figures and the report from its template; :mod:`.reproduction` runs the whole."""

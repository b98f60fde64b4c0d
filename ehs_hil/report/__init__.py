"""Results and reports: the result record (`results`), the paper's claims (`paper`), the
plots of a run and of the paper's figures (`plotting`), the timing figure of a log
(`timing`), a Result rebuilt from a log (`from_log`), the report over many results
(`build`). Imports the rest of the library (logs, simulation, metrics); only the command
line, tests and tools import it, and the loops that save a Result."""

"""Results and reports: the result record (`results`), the paper's claims (`paper`), plots
(`plotting`). Imports the rest of the library; nothing but the command line imports it
back... except the loops that save a Result."""

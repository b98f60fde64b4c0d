"""The controllers: the laws (`controller`), their registry by name (`registry`), the
filters and observers (`filters`), the linear loop design (`loop_design`), the numpy batch
controllers (`batch`). Pure objects stepped once per period; imports ehs_hil.physics only."""

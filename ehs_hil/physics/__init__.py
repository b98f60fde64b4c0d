"""The physics of the axis, one implementation each: parameters (`params`), LuGre friction
(`friction`), the orifice flow law (`hydraulics`), the valve-controlled cylinder (`plant`,
scalar; `batch_plant`, over numpy arrays). Pure: no clock, no bus, no files but the
parameter file reader. Imports nothing of ehs_hil outside this package."""

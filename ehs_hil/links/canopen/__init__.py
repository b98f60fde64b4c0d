"""Link `canopen` (issue 10): a CANopen master for a CiA 408 valve, a CiA 406 encoder and
CiA 404 pressure sensors. Pure parts: `cia408`, `axis`, `budget`, `sync`, `quantiser`,
`dbcgen`, `sdo`; the link itself in `link` (registered as "canopen" when imported)."""

#!/usr/bin/env python3
"""Write the EDS files of the three virtual CANopen devices into eds/ (prints one JSON object).

    python3 tools/make_eds.py [--check]

The files in eds/ are ours (not copied from any vendor): a CiA 408 servo valve, a CiA 406
linear encoder and a CiA 404 three-channel pressure module, each with the CiA 301
communication objects ehs-hil uses (device type, identity, SYNC COB-ID and counter
overflow, EMCY, heartbeat producer and consumer, one RPDO / TPDO with its mapping). The
default PDO mappings are the ones of the default axis file (eds/axis.toml); a master
writes its own mapping at startup anyway. `--check` exits 1 when a file in eds/ differs
from what this script writes (tests/test_canopen_core.py runs it).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parents[1] / "eds"

# CiA 301 data type codes
U8, U16, U32, I8, I16, I32, STR = 0x0005, 0x0006, 0x0007, 0x0002, 0x0003, 0x0004, 0x0009


def _var(index, sub, name, dtype, access, default, pdo=False):
    return (index, sub, name, dtype, access, default, pdo)


def _comm(device_type: int, name: str, product: int, rpdo_map: list[int], tpdo_map: list[int], rpdo: bool) -> list:
    objs = [
        ("VAR", 0x1000, "Device type", [_var(0x1000, 0, "Device type", U32, "ro", f"0x{device_type:08X}")]),
        ("VAR", 0x1001, "Error register", [_var(0x1001, 0, "Error register", U8, "ro", "0")]),
        ("VAR", 0x1005, "COB-ID SYNC", [_var(0x1005, 0, "COB-ID SYNC", U32, "rw", "0x00000080")]),
        ("VAR", 0x1006, "Communication cycle period", [_var(0x1006, 0, "Communication cycle period", U32, "rw", "0")]),
        ("VAR", 0x1008, "Manufacturer device name", [_var(0x1008, 0, "Manufacturer device name", STR, "const", name)]),
        ("VAR", 0x1014, "COB-ID EMCY", [_var(0x1014, 0, "COB-ID EMCY", U32, "ro", "$NODEID+0x80")]),
        ("ARRAY", 0x1016, "Consumer heartbeat time", [
            _var(0x1016, 0, "Number of entries", U8, "ro", "1"),
            _var(0x1016, 1, "Consumer heartbeat time 1", U32, "rw", "0")]),
        ("VAR", 0x1017, "Producer heartbeat time", [_var(0x1017, 0, "Producer heartbeat time", U16, "rw", "0")]),
        ("RECORD", 0x1018, "Identity object", [
            _var(0x1018, 0, "Highest sub-index supported", U8, "ro", "4"),
            _var(0x1018, 1, "Vendor-ID", U32, "ro", "0x00000000"),
            _var(0x1018, 2, "Product code", U32, "ro", f"0x{product:08X}"),
            _var(0x1018, 3, "Revision number", U32, "ro", "0x00010000"),
            _var(0x1018, 4, "Serial number", U32, "ro", "0x00000001")]),
        ("VAR", 0x1019, "Synchronous counter overflow value", [
            _var(0x1019, 0, "Synchronous counter overflow value", U8, "rw", "0")]),
    ]
    if rpdo:
        objs += [
            ("RECORD", 0x1400, "RPDO1 communication parameter", [
                _var(0x1400, 0, "Highest sub-index supported", U8, "ro", "5"),
                _var(0x1400, 1, "COB-ID used by RPDO", U32, "rw", "$NODEID+0x200"),
                _var(0x1400, 2, "Transmission type", U8, "rw", "1"),
                _var(0x1400, 3, "Inhibit time", U16, "rw", "0"),
                _var(0x1400, 5, "Event timer", U16, "rw", "0")]),
            ("RECORD", 0x1600, "RPDO1 mapping parameter", _mapping(0x1600, rpdo_map)),
        ]
    objs += [
        ("RECORD", 0x1800, "TPDO1 communication parameter", [
            _var(0x1800, 0, "Highest sub-index supported", U8, "ro", "5"),
            _var(0x1800, 1, "COB-ID used by TPDO", U32, "rw", "$NODEID+0x180"),
            _var(0x1800, 2, "Transmission type", U8, "rw", "1"),
            _var(0x1800, 3, "Inhibit time", U16, "rw", "0"),
            _var(0x1800, 5, "Event timer", U16, "rw", "0")]),
        ("RECORD", 0x1A00, "TPDO1 mapping parameter", _mapping(0x1A00, tpdo_map)),
    ]
    return objs


def _mapping(index: int, entries: list[int]) -> list:
    subs = [_var(index, 0, "Number of mapped objects", U8, "rw", str(len(entries)))]
    for i in range(1, 9):
        value = entries[i - 1] if i <= len(entries) else 0
        subs.append(_var(index, i, f"Mapped object {i}", U32, "rw", f"0x{value:08X}"))
    return subs


def _map(index: int, sub: int, bits: int) -> int:
    return (index << 16) | (sub << 8) | bits


def valve() -> list:
    objs = _comm(408, "ehs-hil virtual servo valve (CiA 408)", 0x408,
                 [_map(0x6040, 0, 16), _map(0x6308, 0, 32)], [_map(0x6041, 0, 16), _map(0x6301, 1, 16)], rpdo=True)
    objs += [
        ("VAR", 0x6040, "Control word", [_var(0x6040, 0, "Control word", U16, "rw", "0", pdo=True)]),
        ("VAR", 0x6041, "Status word", [_var(0x6041, 0, "Status word", U16, "ro", "0", pdo=True)]),
        ("VAR", 0x6042, "Device mode", [_var(0x6042, 0, "Device mode", I8, "rw", "1")]),
        ("VAR", 0x6043, "Control mode", [_var(0x6043, 0, "Control mode", I8, "rw", "1")]),
        ("RECORD", 0x6300, "Spool position setpoint", [
            _var(0x6300, 0, "Highest sub-index supported", U8, "ro", "1"),
            _var(0x6300, 1, "Setpoint", I16, "rw", "0", pdo=True)]),
        ("RECORD", 0x6301, "Spool position actual value", [
            _var(0x6301, 0, "Highest sub-index supported", U8, "ro", "1"),
            _var(0x6301, 1, "Actual value", I16, "ro", "0", pdo=True)]),
        ("VAR", 0x6308, "Spool position setpoint 32 bit", [
            _var(0x6308, 0, "Spool position setpoint 32 bit", I32, "rw", "0", pdo=True)]),
        ("VAR", 0x6309, "Spool position actual value 32 bit", [
            _var(0x6309, 0, "Spool position actual value 32 bit", I32, "ro", "0", pdo=True)]),
        ("RECORD", 0x6314, "Hold setpoint", [
            _var(0x6314, 0, "Highest sub-index supported", U8, "ro", "1"),
            _var(0x6314, 1, "Hold setpoint", I16, "rw", "0")]),
    ]
    return objs


def encoder() -> list:
    objs = _comm(406, "ehs-hil virtual linear encoder (CiA 406)", 0x406,
                 [], [_map(0x6004, 0, 32)], rpdo=False)
    objs += [
        ("VAR", 0x6004, "Position value", [_var(0x6004, 0, "Position value", I32, "ro", "0", pdo=True)]),
        ("RECORD", 0x6005, "Linear encoder measuring step settings", [
            _var(0x6005, 0, "Highest sub-index supported", U8, "ro", "1"),
            _var(0x6005, 1, "Position step setting", U32, "rw", "1000")]),  # nm: 1 um
    ]
    return objs


def pressure() -> list:
    objs = _comm(404, "ehs-hil virtual pressure module, 3 channels (CiA 404)", 0x404,
                 [], [_map(0x7130, c, 16) for c in (1, 2, 3)], rpdo=False)
    arrays = [
        (0x6130, "AI input PV", 0x0008, "ro", "0"),  # REAL32
        (0x6131, "AI physical unit PV", U32, "rw", "0x004E0000"),  # bar (CiA 303-2)
        (0x6132, "AI decimal digits PV", U8, "rw", "2"),
        (0x7130, "AI input PV INT16", I16, "ro", "0"),
        (0x9130, "AI input PV INT32", I32, "ro", "0"),
    ]
    for index, name, dtype, access, default in arrays:
        pdo = index in (0x6130, 0x7130, 0x9130)
        subs = [_var(index, 0, "Number of channels", U8, "ro", "3")]
        subs += [_var(index, c, f"{name} channel {c}", dtype, access, default, pdo=pdo) for c in (1, 2, 3)]
        objs.append(("ARRAY", index, name, subs))
    return objs


def eds_text(file_name: str, description: str, objs: list) -> str:
    mandatory = [0x1000, 0x1001, 0x1018]
    lines = ["[FileInfo]", f"FileName={file_name}", "FileVersion=1", "FileRevision=0", "EDSVersion=4.0",
             f"Description={description}", "CreatedBy=ehs-hil tools/make_eds.py", "",
             "[DeviceInfo]", "VendorName=ehs-hil", f"ProductName={description}",
             "BaudRate_125=1", "BaudRate_250=1", "BaudRate_500=1", "BaudRate_1000=1",
             "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8", "DynamicChannelsSupported=0",
             "GroupMessaging=0", f"NrOfRXPDO={1 if any(o[1] == 0x1400 for o in objs) else 0}", "NrOfTXPDO=1",
             "LSS_Supported=0", "", "[DummyUsage]", "Dummy0001=0", "Dummy0002=1", "Dummy0003=1", "Dummy0004=1",
             "Dummy0005=1", "Dummy0006=1", "Dummy0007=1", ""]
    indices = [o[1] for o in objs]
    groups = [("MandatoryObjects", [i for i in indices if i in mandatory]),
              ("OptionalObjects", [i for i in indices if i not in mandatory and i < 0x6000]),
              ("ManufacturerObjects", []),
              ]
    device = [i for i in indices if i >= 0x6000]
    groups[1][1].extend(device)
    for title, members in groups:
        lines.append(f"[{title}]")
        lines.append(f"SupportedObjects={len(members)}")
        lines += [f"{n}=0x{i:04X}" for n, i in enumerate(members, 1)]
        lines.append("")
    for kind, index, name, subs in objs:
        code = {"VAR": "0x7", "ARRAY": "0x8", "RECORD": "0x9"}[kind]
        lines.append(f"[{index:04X}]")
        lines.append(f"ParameterName={name}")
        lines.append(f"ObjectType={code}")
        if kind == "VAR":
            _, _, _, dtype, access, default, pdo = subs[0]
            lines += [f"DataType=0x{dtype:04X}", f"AccessType={access}", f"DefaultValue={default}",
                      f"PDOMapping={int(pdo)}", ""]
            continue
        lines += [f"SubNumber={len(subs)}", ""]
        for _, sub, sname, dtype, access, default, pdo in subs:
            lines += [f"[{index:04X}sub{sub:X}]", f"ParameterName={sname}", "ObjectType=0x7",
                      f"DataType=0x{dtype:04X}", f"AccessType={access}", f"DefaultValue={default}",
                      f"PDOMapping={int(pdo)}", ""]
    return "\n".join(lines)


FILES = {
    "ehs_valve_cia408.eds": ("ehs-hil virtual servo valve CiA 408", valve),
    "ehs_encoder_cia406.eds": ("ehs-hil virtual linear encoder CiA 406", encoder),
    "ehs_pressure_cia404.eds": ("ehs-hil virtual pressure module CiA 404", pressure),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="compare with eds/, write nothing")
    args = parser.parse_args(argv)
    differ = []
    for file_name, (description, build) in FILES.items():
        text = eds_text(file_name, description, build())
        path = OUT / file_name
        if args.check:
            if not path.is_file() or path.read_text() != text:
                differ.append(file_name)
        else:
            path.write_text(text)
    json.dump({"folder": str(OUT), "files": sorted(FILES), "differ": differ}, sys.stdout)
    sys.stdout.write("\n")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())

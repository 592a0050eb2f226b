"""The node ids of the tests a JUnit XML report says were skipped, one per line (for a rerun)."""

import sys
import xml.etree.ElementTree as ET
from pathlib import Path


def node_id(classname: str, name: str) -> str:
    if not classname:  # a module skipped whole at collection: its name is the dotted module
        classname, name = name, ""
    parts = classname.split(".")
    for cut in range(len(parts), 0, -1):
        path = Path(*parts[:cut]).with_suffix(".py")
        if path.is_file():
            return "::".join([path.as_posix(), *parts[cut:], *([name] if name else [])])
    raise SystemExit(f"{sys.argv[1]}: no test file for classname {classname!r}")


for case in ET.parse(sys.argv[1]).iter("testcase"):
    if case.find("skipped") is not None:
        print(node_id(case.get("classname", ""), case.get("name", "")))

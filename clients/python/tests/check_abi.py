"""Fails when the ctypes headers of wam_client.abi drift from shm-types (as `wamctl abi` reports).

Usage: python check_abi.py PATH/TO/wamctl
"""

import ctypes
import json
import subprocess
import sys

from wam_client import abi


def main() -> int:
    rust = json.loads(subprocess.run([sys.argv[1], "abi"], check=True, capture_output=True, text=True).stdout)
    errors = []
    if rust["abi_version"] != abi.ABI_VERSION:
        errors.append(f"ABI version: Rust {rust['abi_version']}, Python {abi.ABI_VERSION}")
    py_dtypes = {name: code for code, name in abi.KV_DTYPES.items()}
    if rust.get("kv_dtypes") != py_dtypes:
        errors.append(f"KV dtypes: Rust {rust.get('kv_dtypes')}, Python {py_dtypes}")
    py = {h.__name__: h for h in abi.HEADERS}
    for r in rust["headers"]:
        name = r["name"]
        h = py.get(name)
        if h is None:
            errors.append(f"{name}: no ctypes mirror in wam_client.abi")
            continue
        if h.type_name() != r["type_name"]:
            errors.append(f"{name}: type name {h.type_name()!r}, Rust {r['type_name']!r}")
        if ctypes.sizeof(h) != r["size"]:
            errors.append(f"{name}: size {ctypes.sizeof(h)}, Rust {r['size']}")
        if ctypes.alignment(h) != r["align"]:
            errors.append(f"{name}: alignment {ctypes.alignment(h)}, Rust {r['align']}")
        py_fields = [f[0] for f in h._fields_]
        rust_fields = [f["name"] for f in r["fields"]]
        if py_fields != rust_fields:
            errors.append(f"{name}: fields {py_fields}, Rust {rust_fields}")
        for f in r["fields"]:
            d = getattr(h, f["name"], None)
            if d is None:
                continue
            if (d.offset, d.size) != (f["offset"], f["size"]):
                errors.append(
                    f"{name}.{f['name']}: offset {d.offset} size {d.size}, Rust offset {f['offset']} size {f['size']}"
                )
    if len(py) != len(rust["headers"]):
        errors.append(f"Python mirrors {sorted(py)}, Rust has {[r['name'] for r in rust['headers']]}")
    for e in errors:
        print("ABI drift:", e)
    if not errors:
        fields = sum(len(r["fields"]) for r in rust["headers"])
        print(f"ABI matches: {len(rust['headers'])} headers, {fields} fields")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())

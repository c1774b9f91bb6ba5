"""Generates the gRPC stubs from the repository's proto/ at build time.

The proto folder is `../../proto` beside this package (override with
CYBO_PROTO_DIR). Generated modules land in `cybo_client/_gen/cybo/v1/` and
their imports are rewritten to be package-relative, so nothing is added to
`sys.path`.
"""

import os
import pathlib
import re

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = pathlib.Path(__file__).resolve().parent


def generate(out_root: pathlib.Path) -> None:
    from grpc_tools import protoc  # build dependency

    proto_dir = pathlib.Path(os.environ.get("CYBO_PROTO_DIR", HERE.parent.parent / "proto")).resolve()
    files = sorted(str(p) for p in (proto_dir / "cybo" / "v1").glob("*.proto"))
    if not files:
        raise RuntimeError(f"no .proto files under {proto_dir}/cybo/v1 (set CYBO_PROTO_DIR)")
    gen = out_root / "cybo_client" / "_gen"
    gen.mkdir(parents=True, exist_ok=True)
    include = pathlib.Path(protoc.__file__).parent / "_proto"
    args = ["grpc_tools.protoc", f"-I{proto_dir}", f"-I{include}", f"--python_out={gen}", f"--grpc_python_out={gen}", *files]
    if protoc.main(args) != 0:
        raise RuntimeError("grpc_tools.protoc failed")
    for d in [gen, gen / "cybo", gen / "cybo" / "v1"]:
        (d / "__init__.py").touch()
    for py in (gen / "cybo" / "v1").glob("*.py"):
        text = py.read_text()
        text = re.sub(r"^from cybo\.v1 import", "from cybo_client._gen.cybo.v1 import", text, flags=re.M)
        py.write_text(text)


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        generate(pathlib.Path(self.build_lib))


setup(cmdclass={"build_py": BuildWithStubs})

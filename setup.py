"""Build of the compiled kernels (riskmap._kernels_c); everything else is in pyproject.toml.

The extension is optional: where no C compiler is found the install goes on without it and
riskmap falls back to its numpy kernels (riskmap/_kernels.py says so). -ffp-contract=off keeps
the compiler from fusing multiply-adds, so that the kernels repeat numpy's arithmetic exactly;
the AVX2 path is compiled through per-function target attributes and chosen at run time.
"""

import sys

from setuptools import Extension, setup

args = [] if sys.platform == "win32" else ["-O3", "-ffp-contract=off", "-fno-math-errno"]
setup(
    ext_modules=[
        Extension(
            "riskmap._kernels_c",
            sources=["riskmap/_kernels_c.c"],
            extra_compile_args=args,
            optional=True,
        )
    ]
)

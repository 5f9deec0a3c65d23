"""Build hook for the optional compiled covariance kernel; the package metadata is in setup.cfg.

`momentba_plugin/covariance/_fastpeaks.c` is plain C99 (no Python C-API), loaded with ctypes by
`momentba_plugin/covariance/fastpath.py`. The extension is optional: when it does not compile
(no compiler, another toolchain), pip only warns and the torch code runs instead.
"""
from setuptools import Extension, setup

#: -O3 with reassociation allowed (vectorised sums) but NaN / inf semantics kept (no -ffinite-math-only,
#: the kernel detects NaN cells); the kernel picks AVX-512 / AVX2 / SSE2 at load time (target_clones)
FAST_MATH = ["-O3", "-std=c99", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math",
             "-fassociative-math", "-fno-signed-zeros", "-Wno-psabi"]

setup(
    ext_modules=[
        Extension(
            "momentba_plugin.covariance._fastpeaks",
            sources=["momentba_plugin/covariance/_fastpeaks.c"],
            extra_compile_args=FAST_MATH,
            libraries=["m"],
            optional=True,
        )
    ]
)

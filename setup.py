"""Build hook for the optional compiled covariance kernel; the package metadata is in setup.cfg.

`momentba_plugin/covariance/_fastpeaks.c` is plain C99 (no Python C-API), loaded with ctypes by
`momentba_plugin/covariance/fastpath.py`. The extension is optional: when it does not compile
(no compiler, another toolchain), pip only warns and the torch code runs instead.
"""
from setuptools import Extension, setup

#: -O3, fused multiply-add contraction, no errno and no FP-exception flags from the maths (so that
#: the selects in the loops vectorise); IEEE semantics otherwise: NaN / inf are detected, and the
#: exp's rounding shifter must not be reassociated away (no -ffast-math). The kernel is compiled for
#: AVX-512, AVX2 and SSE2 and picks one at load time (see _fastpeaks.c). -pthread: its helper threads.
COMPILE_ARGS = ["-O3", "-std=c99", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-Wno-psabi",
                "-pthread"]

setup(
    ext_modules=[
        Extension(
            "momentba_plugin.covariance._fastpeaks",
            sources=["momentba_plugin/covariance/_fastpeaks.c"],
            extra_compile_args=COMPILE_ARGS,
            extra_link_args=["-pthread"],
            libraries=["m"],
            optional=True,
        ),
        Extension(  # the tracker's correlation kernels, built and loaded the same way (frontend/fastcorr.py)
            "momentba_plugin.frontend._fastcorr",
            sources=["momentba_plugin/frontend/_fastcorr.c"],
            extra_compile_args=COMPILE_ARGS,
            libraries=["m"],
            optional=True,
        ),
    ]
)

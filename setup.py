"""Build hook for the optional compiled kernels; the package metadata is in setup.cfg.

`momentba_plugin/covariance/_fastpeaks.c`, `momentba_plugin/frontend/_fastcorr.c` and
`momentba_plugin/ba/_fastba.c` are plain C99 (no Python C-API), loaded with ctypes by
`covariance/fastpath.py`, `frontend/fastcorr.py` and `ba/fastba.py` (`momentba_plugin/native.py`
finds them). Each extension is optional: when it does not compile (no compiler, another toolchain),
pip only warns and the numpy / torch code runs instead.
"""
from setuptools import Extension, setup

#: -O3, fused multiply-add contraction, no errno and no FP-exception flags from the maths (so that
#: the selects in the loops vectorise); IEEE semantics otherwise: NaN / inf are detected, and the
#: exp's rounding shifter must not be reassociated away (no -ffast-math). The kernel is compiled for
#: AVX-512, AVX2 and SSE2 and picks one at load time (see _fastpeaks.c). -pthread: its helper threads.
COMPILE_ARGS = ["-O3", "-std=c99", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-Wno-psabi",
                "-pthread"]
#: the BA core: double precision, no fused multiply-add contraction (so that a build with -march=native
#: gives the numbers of the baseline build on every CPU), no errno from sqrt (inlined)
BA_COMPILE_ARGS = ["-O3", "-std=c99", "-ffp-contract=off", "-fno-math-errno"]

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
        Extension(  # the BA's normal equations and Schur reduction, float64, loaded the same way (ba/fastba.py)
            "momentba_plugin.ba._fastba",
            sources=["momentba_plugin/ba/_fastba.c"],
            extra_compile_args=BA_COMPILE_ARGS,
            libraries=["m"],
            optional=True,
        ),
    ]
)

"""Benchmarks: measured figures against named targets, printed as tables by ``bore bench ...``.

==================  ==============================================================================
module              measures
==================  ==============================================================================
``targets``         ``BENCH_TARGETS`` (speed/memory targets) and ``ACCEPTANCE`` (accuracy limits)
``accuracy``        registration, grid, foreign-body and straightness accuracy (``bore bench accuracy``)
``family``          the damage family of issue 18 through the ingest path (``bore bench accuracy --family``)
``registration``    the method's Table 2, the Open3D peer, live throughput (``bore bench registration``)
``ingest``          whole ``bore ingest`` / ``bore query`` processes: wall s, peak RSS (``bore bench ingest``)
``fleet``           a synthesised fleet-size store and its queries (``bore bench fleet``)
``trolley``         extraction throughput, pixels-to-grid accuracy (``bore bench extraction|trolley``)
==================  ==============================================================================

The submodules are not imported here: each pulls in the libraries it measures.
"""

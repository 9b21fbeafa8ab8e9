"""What the tests and the benchmarks share, so that neither imports the other:
where the real samples are (:mod:`.data_paths`), the oracles run against
our code (svox2's renderer, :mod:`.svox2_oracle`; PeRFception's own release
hooks, :mod:`.perfception_oracle`, with the Lightning release writer
:mod:`.lightning_release`), the catalogue of bad inputs every program must
refuse cleanly (:mod:`.bad_inputs`) and running a program in this process
(:mod:`.in_process`). Not part of the installed package: it lives beside
``tests/`` and ``bench/`` and reads ``../shared``.
"""

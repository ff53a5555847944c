"""Scripts around the reference libraries mosmap is checked against (vdbfusion, MinkowskiEngine).

Not part of the installed package. Run them from the repository root as modules, e.g.
`python -m tools.vdbfusion_parity fixtures`; `tools.parity` holds what they and `benchmarks/` share.
"""

"""What every package of GTRL-JAX shares and that needs no simulator or model code: the one
error type for bad user input (`gtrl_common.errors`) and frozen-dataclass configs as
command-line flags (`gtrl_common.dataclass_flags`). Standard library only."""

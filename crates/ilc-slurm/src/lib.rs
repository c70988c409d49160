//! ilc-slurm (under construction).

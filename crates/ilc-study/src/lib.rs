//! ilc-study (under construction).

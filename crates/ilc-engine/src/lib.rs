//! ilc-engine (under construction).

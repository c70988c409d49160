//! ilc-core (under construction).

//! ilc-store (under construction).

//! The paper's physical model of the pump.

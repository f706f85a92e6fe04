//! What the bench's hardware is and says, shared by the simulated unit and the host: the
//! Honeywell 40PC001B sensors, the line transducers and the ADC (their transfer functions
//! and the channel layout), and the OHAUS balance's print lines and its simulation.
//!
//! It sits below both the unit and the host core, so neither has to import the other. No
//! I/O, no async: it may depend on nothing of pumpbench's but the model.
pub mod balance;
pub mod sensor;

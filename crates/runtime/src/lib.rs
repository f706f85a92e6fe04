//! The runtime of pumpbench: tokio and the operating system. The links (serial, pseudo-
//! terminal, SocketCAN, slcan, memory), the async session around the sans-IO sequencer and
//! host core, the run plan and its execution, the balance tasks and the OHAUS port, the
//! simulated unit's and balance's tasks, the disk checks, and the live servers (the web page
//! and the Foxglove WebSocket server).
//!
//! The sans-IO layers below (protocol, model, bench, unit, host core, record) never see
//! tokio; everything that waits, opens a device or serves a socket is here.
#![warn(missing_docs)]
pub mod balance_port;
pub mod balances;
pub mod disk;
pub mod experiment;
pub mod link;
pub mod live;
pub mod plan;
pub mod run_request;
pub mod session;
pub mod sim_balance;
pub mod subscribers;
pub mod unit_task;

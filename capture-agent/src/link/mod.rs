//! The link to the host: transports, the bounded send queue, the rate
//! budget, and the streaming loop that joins a camera source to them.

pub mod budget;
pub mod queue;
pub mod secure;
pub mod stream;
pub mod transport;

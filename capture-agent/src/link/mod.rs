//! The link to the host: transports, the bounded send queue, and the
//! streaming loop that joins a camera source to them.

pub mod queue;
pub mod secure;
pub mod stream;
pub mod transport;

//! The hop stamps a bridge keeps for `x2c bench hosts` when `X2C_BRIDGE_HOPS` names a
//! directory (`x2c_bridge::hops` records them): the line format both sides read, here because
//! the `x2c` command links no Zenoh and so not the bridge.

/// The variable the bridge reads at start.
pub const ENV: &str = "X2C_BRIDGE_HOPS";
/// Rows kept at most (a bench sends a few hundred vectors; a forgotten variable cannot grow
/// a long-running bridge without bound).
pub const MAX_ROWS: usize = 100_000;

/// One control vector at one bridge.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Row {
    /// At the sending bridge.
    Sent {
        /// The bridges' own sequence number (`Meta::seq`).
        seq: u64,
        /// When its thread woke for it; 0 if it did not sleep first.
        woke_ns: u64,
        /// When its put began.
        put_ns: u64,
        /// When the put returned.
        put_done_ns: u64,
    },
    /// At the receiving bridge, for a vector its Zenoh callback delivered.
    Delivered {
        /// The bridges' own sequence number (`Meta::seq`).
        seq: u64,
        /// The vector's own `seq`.
        msg_seq: u64,
        /// When Zenoh's callback began.
        arrived_ns: u64,
        /// When its publish to the local consumer began (the consumer may take it before the
        /// publish returns, so its end is no stamp).
        publish_ns: u64,
    },
}

impl Row {
    /// One line: `sent <seq> <woke> <put> <put_done>` or `delivered <seq> <msg_seq> <arrived>
    /// <publish>`.
    pub fn line(&self) -> String {
        match *self {
            Row::Sent {
                seq,
                woke_ns,
                put_ns,
                put_done_ns,
            } => format!("sent {seq} {woke_ns} {put_ns} {put_done_ns}"),
            Row::Delivered {
                seq,
                msg_seq,
                arrived_ns,
                publish_ns,
            } => format!("delivered {seq} {msg_seq} {arrived_ns} {publish_ns}"),
        }
    }

    /// The inverse of [`Row::line`]; `None` for anything else.
    pub fn parse(line: &str) -> Option<Row> {
        let mut f = line.split_whitespace();
        let kind = f.next()?;
        let mut n = || f.next()?.parse::<u64>().ok();
        let (a, b, c, d) = (n()?, n()?, n()?, n()?);
        match kind {
            "sent" => Some(Row::Sent {
                seq: a,
                woke_ns: b,
                put_ns: c,
                put_done_ns: d,
            }),
            "delivered" => Some(Row::Delivered {
                seq: a,
                msg_seq: b,
                arrived_ns: c,
                publish_ns: d,
            }),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_reads_back_as_written_and_anything_else_is_none() {
        for r in [
            Row::Sent {
                seq: 3,
                woke_ns: 10,
                put_ns: 20,
                put_done_ns: 25,
            },
            Row::Delivered {
                seq: 3,
                msg_seq: 10_003,
                arrived_ns: 300,
                publish_ns: 320,
            },
        ] {
            assert_eq!(Row::parse(&r.line()), Some(r));
        }
        assert_eq!(Row::parse("sent 1 2 3"), None);
        assert_eq!(Row::parse("other 1 2 3 4"), None);
        assert_eq!(Row::parse(""), None);
    }
}

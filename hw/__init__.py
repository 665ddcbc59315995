"""Everything across the wire to hardware: messages, key expressions, the Zenoh link, bridges."""

"""huntswarm world: true physics, the escaping target, sensors and the radio medium."""

"""The physics: typed plant parameters, the cavity, mechanics, piezo, microphonics,
amplifier and beam, the plant and its compiled step core (no ROS, no file I/O)."""

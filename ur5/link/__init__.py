"""The real UR5 link: packets, URScript, dashboard, communicator, link arm and the emulator."""

"""The real arm's servos over Dynamixel Protocol 1.0: control tables, packets, driver, emulator."""

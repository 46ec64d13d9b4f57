"""Layer 3: devices (simulated, live driver, replay), the servo loop and recording."""

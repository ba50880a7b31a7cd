"""The simulated world: subject, body, tissue contact, sensors and the MuJoCo scene."""

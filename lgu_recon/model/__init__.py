"""The DROID-SLAM / LGU-SLAM network: encoders, update operator, LGU's correlation additions,
and checkpoint loading."""

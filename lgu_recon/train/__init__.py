"""Training the LGU-SLAM (or DROID-SLAM) network: data, the unrolled update loop, losses, trainer."""

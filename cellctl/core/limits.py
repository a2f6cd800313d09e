"""Physical limits of the cell's hardware: one home for each number that several layers check.

Each constant says where its figure comes from; change it here and every check follows.
"""

from __future__ import annotations

# raw counts: the top of the pressure scale the cell relies on every TakkTile sensor to show; at
# or above it a reading counts as saturated (the bridge treats it as the ceiling). The hardware
# has no single figure: RightHand's firmware (reflex-ros-pkg firmware/reflex-takktile/tactile.c)
# streams the sensor's high byte remapped to 56..310 raw, wrapping past 310, and the driver
# reports raw - offset, so each sensor tops out at 310 - its own zero (4..254 for the shipped
# reflex_driver/yaml/tactile_calibrate.yaml, 26 of its 27 sensors at 144 or more). 127 (the
# figure of a public ReFlex simulation) stays the cell's scale; the ROS backend reports a sensor
# at its own top, or wrapped past it, at this value (drivers/reflex/hand.py; docs/hardware.md)
TACTILE_SATURATION = 127.0

# rad: the widest joint command the cell sends to a ReFlex finger (flex) or the preshape
# (message validation, command clipping and the demonstration CSV range agree on it)
JOINT_LIMIT = 3.2

# raw counts: the lowest pressure threshold a close may be given (the policy's predicted spt_k
# and the supervisor's command both clip to it). TakkTile sensors rest at an offset around zero
# (about ±3 counts on the ReFlex hand; the sim draws offsets with σ 1.5 and noise with σ 0.7),
# so a threshold below this would stop a close at the first touch or at no touch at all
THRESHOLD_FLOOR = 5.0

# raw counts: a reading below this is no reading. TakkTile sensors rest within a few counts of
# zero (the ReFlex hand: about ±3; the sim: offsets σ 1.5, noise σ 0.7), so a sensor this far
# below it is broken, unplugged or mis-calibrated, and its finger cannot feel what it presses:
# the bridge will not close on it (a blind finger squeezes unchecked)
SENSOR_FLOOR = -20.0

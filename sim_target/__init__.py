"""The virtual servo-valve drive: nonlinear asymmetric-cylinder plant and a CAN node around it."""

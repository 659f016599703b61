"""The MPC problems the proxy builds and the cloud solves: dense (paper eq. 3-4), sparse, separate form, LTI helpers."""

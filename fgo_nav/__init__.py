"""fgo_nav: factor-graph GNSS RTK + MEMS IMU navigation for land vehicles in cities."""

__version__ = "0.1.0"

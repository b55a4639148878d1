"""Memory: Kalman-filter target memory that keeps identity through occlusion (never imports sim)."""

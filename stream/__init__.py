"""torquematch.stream: the online side. Wire protocols, the per-stream feature
window, SPRING subsequence DTW, the matcher and the daemon. Uses ``index``."""

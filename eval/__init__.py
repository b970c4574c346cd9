"""eval: closed-loop rollouts, success tables with error bars, videos and plots."""

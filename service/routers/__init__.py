"""One router per endpoint group: plan, model (encode/predict/retrieve), info, health (+ metrics)."""

# MLflow tracking (navllm/tracking). The default store is a sqlite file in the launch
# directory; point `uri` at a server (http://127.0.0.1:5000) to share one store.
# The schema, TrackingConfig (navllm/tracking/config.py), gives these values' types.
defaults:
  - tracking_schema
  - _self_

uri: sqlite:///mlflow.db
experiment: navllm-${profile.name}

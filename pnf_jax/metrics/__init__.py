"""Official-equivalent motion-forecasting metrics: WOMD (`womd`) and nuScenes (`nuscenes`)."""

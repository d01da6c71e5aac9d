"""Running a scenario without ROS: configuration files -> Scenario, the in-process engine
(compiled block loop), the series of a run."""

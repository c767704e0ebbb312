"""Sources of samples: SUMO simulation, ScenarioNet, nuScenes and Argoverse 2 through their devkits."""

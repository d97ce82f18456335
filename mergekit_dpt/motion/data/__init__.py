"""Motion data: the sample layout and loader, the crowd simulator, ETH/UCY and Social-Transmotion readers."""

"""Research tools: loss landscapes and pictures."""

proxy:
  ros__parameters: {}

plant:
  ros__parameters: {}
